"""Datasets on disk: robot episodes (LeRobot v3 layout) and, later, the training stages' records."""
