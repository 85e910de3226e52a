"""trnet.data: scene records, readers, windowing and batching."""
