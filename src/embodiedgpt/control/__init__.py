"""Closed loop around the simulators: recording demonstrations, evaluating policies, reports."""
