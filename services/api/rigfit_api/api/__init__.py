"""The HTTP layer: dependencies, schemas and routes (docs/contract.md, HTTP)."""
