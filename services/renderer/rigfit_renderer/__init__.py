"""rigfit's render worker: the only package that imports bpy.

Import bpy lazily (inside functions or in modules that only the worker process loads), so that
`import rigfit_renderer` stays cheap and tools can read its pure-Python parts.
"""
