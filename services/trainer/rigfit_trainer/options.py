"""Job options: defined once in the job contract, rigfit_proto.job (docs/contract.md "Job options").

Re-exported here so `from rigfit_trainer.options import parse_options` keeps working.
"""

from rigfit_proto.job import (DEFAULT_BUDGET, DEFAULT_METHOD, FALLBACK_METHOD, INTERNAL_METHOD_OPTIONS,
                              MAX_DEPTH, METHODS, Budget, BudgetOptions, JobOptions, OptionError, parse_options,
                              resolve_method)

__all__ = ["DEFAULT_BUDGET", "DEFAULT_METHOD", "FALLBACK_METHOD", "INTERNAL_METHOD_OPTIONS", "MAX_DEPTH",
           "METHODS", "Budget", "BudgetOptions", "JobOptions", "OptionError", "parse_options", "resolve_method"]
