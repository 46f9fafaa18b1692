"""selfpose: self-learning 6DoF object pose estimation for RGB-D data.

The library: pure functions and small classes, no Prefect. ``selfpose/tasks/`` wraps it in
Prefect tasks and ``selfpose/flows/`` composes them.
"""

__version__ = "0.1.0"
