"""Mission files shipped with the package (the embedded default and the paper's simulations)."""
