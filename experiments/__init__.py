"""The studies (``python -m experiments.<study>`` from the repository root); the library never imports them."""
