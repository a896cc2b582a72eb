"""Exploration (the random walk of u) and the HDF5 dataset store."""
