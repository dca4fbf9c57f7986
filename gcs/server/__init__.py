"""The station's servers: the REST/WebSocket app and the viser 3D view."""
