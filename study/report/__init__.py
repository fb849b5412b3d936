"""From parquet to figures and text: plots and notebooks (``plots``), the README's claims (``claims``)."""
