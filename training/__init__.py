"""The layers of a training run under train.py; the README's "Layout" walks through them."""
