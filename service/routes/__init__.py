"""The HTTP routes, one module per concern; each reaches the service through ``app.state``."""
