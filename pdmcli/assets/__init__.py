"""Files shipped inside the package (read with :mod:`importlib.resources`, never by a path into the source tree)."""
