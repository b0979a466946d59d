"""Adapters that put the HOCBF shield on simulators other than our own.

* :mod:`safe_torchrl.integrations.vmas` — VMAS (``pip install safe_torchrl[vmas]``).

Nothing here is imported eagerly: each adapter imports its simulator only when it is used.
"""
