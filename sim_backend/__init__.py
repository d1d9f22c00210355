"""PyBullet simulation of modular robots.

- :mod:`sim_backend.urdf`: URDF of any design, generated from the module catalog;
- :mod:`sim_backend.env`: :class:`~sim_backend.env.ModularEnv`, one design in its
  own PyBullet world with a small Gymnasium-style API;
- :mod:`sim_backend.rollouts`: smooth random actions, parallel collection and
  the on-disk rollout format;
- :mod:`sim_backend.backend`: :class:`~sim_backend.backend.SimBackend`, the
  daemon's ``sim`` backend.

Nothing is imported here, so ``import sim_backend`` stays cheap.
"""
