"""Data layer: WOMD TFRecord I/O, scenario parsing, the preprocessed cache and the loader."""
