"""rigfit's fitting methods (PyTorch). Talks to render workers through rigfit_proto; never imports bpy."""
