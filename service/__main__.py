"""``python -m service serve`` is ``nhuman serve``."""

from service.cli import main

main()
