"""``python -m service.cli``: the ``casrl`` command."""

from service.cli import main

main()
