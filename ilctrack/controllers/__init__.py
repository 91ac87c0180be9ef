"""Controllers: MPC, direct collocation and the ILC learning laws.

Each holds its parameters and what it precomputed from a
:class:`~ilctrack.problem.TrackingProblem`; none of them sees the actual plant.
"""
