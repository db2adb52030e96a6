#!/bin/sh
# Write nginx's config and its upstream blocks, start nginx, and keep the blocks equal to
# the replicas' addresses.
#
# Passive health checks (max_fails, fail_timeout) need upstream blocks, and open-source
# nginx before 1.27.3 resolves the names in them only when it loads its config; a replica
# that restarts comes back at a new address (podman and Docker alike). So a watcher
# resolves the service name every TRFP_LB_WATCH_S seconds and, when the set of addresses
# changed, rewrites the blocks and reloads nginx (a graceful reload: requests in flight
# finish on the old worker).
#
#   TRFP_UPSTREAM          host:port of the replicas' HTTP (default policy:8000)
#   TRFP_GRPC_UPSTREAM     host:port of their gRPC (default policy:8001)
#   TRFP_LB_FAIL_TIMEOUT   how long a replica that failed a try is skipped (default 5s)
#   TRFP_LB_CONNECT_TIMEOUT  connect timeout to a replica (default 500ms)
#   TRFP_LB_WATCH_S        seconds between two resolutions of the name (default 1)
#   LB_RENDER_ONLY=DIR     write nginx.conf and upstreams.conf into DIR and exit (tests)
set -eu
http_upstream=${TRFP_UPSTREAM:-policy:8000}
grpc_upstream=${TRFP_GRPC_UPSTREAM:-policy:8001}
fail_timeout=${TRFP_LB_FAIL_TIMEOUT:-5s}
connect_timeout=${TRFP_LB_CONNECT_TIMEOUT:-500ms}
watch_s=${TRFP_LB_WATCH_S:-1}
conf_dir=${LB_RENDER_ONLY:-/etc/nginx}
template=${LB_TEMPLATE:-/etc/nginx/nginx.conf.template}

# An upstream block named $1 with one server per IPv4 address of the host in $2 (host:port).
upstream() {
  host=${2%:*}
  port=${2##*:}
  echo "upstream $1 {"
  echo "  zone $1 64k;"
  addresses=$(getent ahostsv4 "$host" 2>/dev/null | awk '{ print $1 }' | sort -u)
  if [ -z "$addresses" ]; then
    # No replica resolves now: nginx needs a server; a down one answers 502 at once.
    echo "  server 127.0.0.1:$port down;"
  fi
  for address in $addresses; do
    echo "  server $address:$port max_fails=1 fail_timeout=$fail_timeout;"
  done
  echo "}"
}

render() {
  upstream policy_http "$http_upstream"
  upstream policy_grpc "$grpc_upstream"
}

render > "$conf_dir/upstreams.conf"
sed -e "s|__FAIL_TIMEOUT__|$fail_timeout|g" -e "s|__CONNECT_TIMEOUT__|$connect_timeout|g" \
  -e "s|/etc/nginx/upstreams.conf|$conf_dir/upstreams.conf|" "$template" > "$conf_dir/nginx.conf"
[ -z "${LB_RENDER_ONLY:-}" ] || exit 0

watch() {
  while sleep "$watch_s"; do
    render > "$conf_dir/upstreams.conf.new"
    if cmp -s "$conf_dir/upstreams.conf.new" "$conf_dir/upstreams.conf"; then
      continue
    fi
    mv "$conf_dir/upstreams.conf.new" "$conf_dir/upstreams.conf"
    echo "lb: the replicas are now at $(awk '/max_fails/ { printf "%s ", $2 }' "$conf_dir/upstreams.conf")- reloading nginx" >&2
    nginx -s reload || echo "lb: nginx reload failed" >&2
  done
}
watch &
exec nginx -g 'daemon off;'
