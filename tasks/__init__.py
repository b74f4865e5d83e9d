"""Thin Prefect tasks over tacpat's functions (retries, names, artifacts); the work is in tacpat/."""
