"""tacpat."""
