"""Scripted experts: Meta-World's own policies and our differential-IK Franka Kitchen experts."""
