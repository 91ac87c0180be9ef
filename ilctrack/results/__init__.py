"""Results: run folders, metrics, provenance, re-run checks, comparison tables."""
