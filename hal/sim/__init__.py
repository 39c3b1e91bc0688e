"""The simulated car and world: vehicle dynamics, drift equilibrium, camera rendering."""
