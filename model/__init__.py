"""model: a small PaLI-style vision-language-action model in JAX that writes actions as text."""
