"""The HTTP layer: dependencies, schemas and routes (CONTRACT.md, HTTP)."""
