"""The numerical core: model, LGL transcription, OCP, controller, runtime (numpy, CasADi, SciPy; no ROS)."""
