"""Exit codes and the interrupt line shared by the program's start and its commands."""

# 128 + SIGINT: what a shell reports for a command stopped with Ctrl-C.
INTERRUPTED = 130
INTERRUPTED_MESSAGE = "interrupted: no result written"
