"""Bridges to frameworks built on BoTorch, each imported only when used.

- :mod:`prefopt.integrations.ax`: ``PreferenceGP`` in Ax's modular BoTorch
  generator (preferential BO and preference exploration).
"""
