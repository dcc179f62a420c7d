"""Motion tokens (agent vocabulary, tokenization, detokenization) and map-token features."""
