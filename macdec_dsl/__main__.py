"""``python -m macdec_dsl`` runs the ``macdec`` command line."""

from .cli import app

if __name__ == "__main__":
    app(prog_name="macdec")
