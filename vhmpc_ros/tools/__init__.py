"""Tools around the product: the vhmpc CLI, demo orchestration, simulation, theory, experiments, plotting."""
