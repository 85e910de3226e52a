"""Files: atomic writes (:mod:`~trnet.io.atomic`), hashed safetensors files
(:mod:`~trnet.io.tensorfile`), head checkpoints (:mod:`~trnet.io.checkpoint`), shards
(:mod:`~trnet.io.shards`), provenance (:mod:`~trnet.io.provenance`), proposal caches
(:mod:`~trnet.io.cache`) and weights folders (:mod:`~trnet.io.weights`)."""
