"""TRFP: Truncated Rectified Flow Policy, trained with PyTorch (see the README's layout)."""
