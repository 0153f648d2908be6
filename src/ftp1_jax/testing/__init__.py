"""Helpers for tests and benchmarks, importable from the installed package (nothing puts ``tests/`` on a path).

- ``fakes``: ``fake_obs`` (a model ``Observation``) and ``fake_batch`` (a trainer batch dict) with random
  contents for any ``ModelConfig``, as openpi's ``fake_obs``;
- ``toy_model``: a toy NNX model and data section with FTP-1's training interface;
- ``timing``: ``time_train_steps``, the step timing every training benchmark reports.

A layer beside ``policies`` and ``tools``: it reads ``models``, ``data`` and ``training`` and nothing above.
"""
