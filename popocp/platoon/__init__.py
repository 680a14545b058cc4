"""Kinematic control of vehicle platoons by task-priority inverse kinematics (Antonelli & Chiaverini, 2006)."""
