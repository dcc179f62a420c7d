"""The bridge to the official WOSAC evaluator (TensorFlow, run in its own .venv-wosac) and test scenes."""
