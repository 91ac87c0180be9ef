"""The ``ilctrack`` command line: thin commands that parse arguments and call the library."""

# Set by the program's start (ilctrack.__main__) for `ilctrack learn ...` before it imports
# ilctrack.cli.app: then only the learn commands are registered (a faster `learn step`).
LEARN_ONLY = False
