"""Experiment harness: a composition root that wires the simulated world (``clients``) to
the estimator (``server.service``). Nothing in core, protocol or service imports it."""
