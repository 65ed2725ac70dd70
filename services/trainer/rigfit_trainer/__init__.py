"""rigfit's fitting methods (PyTorch). Talks to render workers through rigfit_proto; never imports bpy.

Importing the package sets OMP_WAIT_POLICY=PASSIVE unless the environment names a policy (torch, imported
only by this package's modules, reads it when it loads): OpenMP threads that spin after each of torch's
parallel regions starve the numpy / LAPACK calls between them and the render workers on the same cores
(docs/speed.md, "On an idle machine; idle OpenMP threads")."""

import os

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
