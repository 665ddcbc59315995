"""The simulated plant: the arm, its valves and scene, and the `sopra bridge sim` process."""
