"""rosbag2 storage for Imu and Vector3Stamped series, one module per concept (public API: io.bag).

- protocols: the records and the reader/writer protocols every storage implements
- typeinfo: message definitions and type hashes; rosbags' generic CDR fallback
- metadata: opening a bag (metadata.yaml, storage sniffing) and the written metadata.yaml
- outgoing: the validated topics to write and their log-time merge order
- mcap_format: MCAP records (parsing, chunk decompression, linear scan, encoding helpers)
- storage_mcap_reader / storage_mcap_writer: MCAP in bulk (numpy views, no per-message Python)
- storage_sqlite3: the SQLite3 storage (reader and writer)
- reader / writer: topic listing and selection over any storage; the atomic bag directory
"""
