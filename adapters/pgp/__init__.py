"""PGP adapter and pure-PyTorch port."""
