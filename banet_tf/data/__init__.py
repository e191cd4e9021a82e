"""Datasets: indexes of files on disk, and the real scenes that ship with dependencies."""
