"""Sweeps: many seeded runs of one scenario in batches, their outcome classes and figures."""
