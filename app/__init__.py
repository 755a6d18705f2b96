"""fuzzy-mtled app: CLI, case files, Taichi initialisation, the step loop, recordings and results."""
