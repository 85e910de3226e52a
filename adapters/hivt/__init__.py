"""HiVT adapter and pure-PyTorch port."""
