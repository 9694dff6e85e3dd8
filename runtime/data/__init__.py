"""Package data of the runtime: the built-in sample avatar and motion."""
