"""Training shards: the record schema, the Parquet and HDF5 writers, and readers."""
