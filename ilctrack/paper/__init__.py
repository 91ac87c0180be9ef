"""The paper's setup as configs, and its figures and Table 1."""
