#!/bin/sh
# Use the container's own DNS server (127.0.0.11 under Docker, the network's gateway under
# podman) so nginx re-resolves the scaled service name while it runs.
set -eu
resolver=$(awk '/^nameserver/ { print $2; exit }' /etc/resolv.conf)
case "$resolver" in *:*) resolver="[$resolver]" ;; esac
sed -e "s|__RESOLVER__|${resolver}|" -e "s|__UPSTREAM__|${TRFP_UPSTREAM:-policy:8000}|" \
  -e "s|__GRPC_UPSTREAM__|${TRFP_GRPC_UPSTREAM:-policy:8001}|" \
  /etc/nginx/nginx.conf.template > /etc/nginx/nginx.conf
exec nginx -g 'daemon off;'
