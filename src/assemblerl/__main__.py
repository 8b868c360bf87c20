"""The ``assemblerl`` command (also ``python -m assemblerl``): PyTorch's vector path is
pinned first (:func:`~assemblerl.provenance.pin_vector_path`), before anything imports
the modules that load PyTorch and run its first operation, then the typer app runs."""

from __future__ import annotations


def main() -> None:
    from assemblerl.provenance import pin_vector_path  # loads no PyTorch

    pin_vector_path()
    from assemblerl.cli import app

    app()


if __name__ == "__main__":
    main()
