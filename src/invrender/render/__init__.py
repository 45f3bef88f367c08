"""Rendering: counter-based sampling, the direct-lighting integrator, boundary (edge) terms, ir.render."""
