"""The service: the control loop, the REST API, the viser view and the dashboard."""
