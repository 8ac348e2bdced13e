"""The solve-time benchmark of vhmpc_ros against its baselines (``vhmpc bench``)."""
