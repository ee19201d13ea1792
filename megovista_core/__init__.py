"""MEgoVista core library: pure geometry, camera models, recordings, stages and metrics.

Nothing in this package imports a web framework, a task queue, a database or an object store.
"""

__version__ = "0.1.0"
