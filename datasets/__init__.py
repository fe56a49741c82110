"""Data loaders. Every loader implements :class:`lvio.datasets.base.Dataset`."""
