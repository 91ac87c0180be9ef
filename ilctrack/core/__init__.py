"""The mathematics: signals, LTI models, lifted operators, QPs, observers, the trial protocol.

numpy, scipy and cvxpy only: nothing here imports pydantic or any package above it."""
