"""Where frames come from: simulated cameras, recordings, real devices (optional extras)."""
