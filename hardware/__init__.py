"""Hardware backends (arm, camera) and their descriptions; imports nothing from the runtime."""
