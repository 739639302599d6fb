"""Machinery used everywhere: the device and the environment switches, atomic file writes, the version.

* :mod:`~efis_nb.util.device`: device and dtype choice, ``EFIS_PRESET`` / ``EFIS_DEVICE`` / ``EFIS_PROGRESS``;
* :mod:`~efis_nb.util.atomic`: files written atomically (temporary file, fsync, rename).
"""
