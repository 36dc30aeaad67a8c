"""Experiment drivers: scripts that train, sample and score to answer one question (replication, the learning
ladder, identification, fidelity, photos, meshing, fusion); run as ``python -m bench.experiments.NAME``."""
