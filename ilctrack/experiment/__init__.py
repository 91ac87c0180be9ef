"""From a config to trials: the problem a law sees, the plant it runs on, the one trial loop."""
