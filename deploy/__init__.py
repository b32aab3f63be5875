"""Deployment helpers of the docker-compose stack (run with ``python -m deploy.<name>``)."""
