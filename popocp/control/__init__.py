"""Closed-loop control: disturbances of the true robots, observers of the swarm, and the receding-horizon loop."""
