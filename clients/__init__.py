"""Clients of the trfp policy service (no torch): ``HttpPolicy`` and ``GrpcPolicy``, both a
``RemotePolicy``, and Gymnasium helpers."""
