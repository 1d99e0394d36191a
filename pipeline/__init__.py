"""Stage one: raw LIBERO HDF5 -> frame-level frozen embeddings, RGB targets and windows, as Zarr shards."""
