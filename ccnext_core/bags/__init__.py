"""rosbag2 storage without a ROS runtime: MCAP and sqlite3 reading (damage-tolerant) and writing.

Holds: ``io`` (``BagReader``, ``BagWriter``, ``iter_stereo_frames``, ``detect_stereo_topics``,
``read_images``, ``reindex_bag``), ``mcap_records`` (the MCAP record layer), ``mcap_reader``
(``McapFile``: every chunk CRC-checked), ``mcap_writer`` (``McapWriter``), ``sqlite`` (``SqliteFile``),
``metadata`` (metadata.yaml v8), ``damage`` (``Damage``), ``reindex`` (rebuild a bag whose writer
died), ``zstd_compat``, ``params_file`` (``read_params_file``: ROS 2 ``--params-file`` YAML).

May import: ``stereo`` (camera infos, image buffers, pairing) and ``ccnext_core.errors``.
"""
