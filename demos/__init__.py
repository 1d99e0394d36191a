"""Scripted-expert demonstrations recorded in the simulator, in the raw LIBERO HDF5 layout."""
