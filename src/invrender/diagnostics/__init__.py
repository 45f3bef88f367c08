"""User-facing checks: gradients against finite differences, aware of Monte Carlo noise."""
