"""What several test modules build: a tiny trained run, the stub trainer, hand-made dataset folders.

Not a test module (pytest collects ``test_*.py`` only), so a test imports from here and never from another test
module: a test module imported by another runs its module-level code twice and couples their order. Importable
as ``builders`` because pytest's default ``prepend`` import mode puts ``tests/`` (``conftest.py``'s folder) on
``sys.path``; ``multiprocessing`` spawn children inherit that path.
"""
