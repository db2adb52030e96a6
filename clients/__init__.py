"""Clients of the trfp policy service: ``RemotePolicy`` and Gymnasium helpers (no torch)."""
