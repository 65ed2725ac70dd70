"""Fitting methods. Each takes a prepared target, a ControlSpace and a render function and returns its best
parameters; see base.py for the contract. `METHODS` maps the CLI/job names to their classes."""
