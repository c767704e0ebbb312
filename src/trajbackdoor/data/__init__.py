"""Data: the on-disk dataset format, maps, and the sources that fill them."""
