"""One module per resource: health, rigs, jobs."""
