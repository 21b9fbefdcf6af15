"""An example plug-in method for mocapdeform: see :mod:`my_method.fit` and docs/methods.md."""
