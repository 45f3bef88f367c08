"""The integrators: direct lighting at camera hits (direct.py) and unidirectional path tracing with path replay
(path.py)."""
