"""Sub-commands of the vhmpc CLI, one module each."""
