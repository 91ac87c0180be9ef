"""Learning sessions on a real machine: the trial loop cut at every experiment."""
