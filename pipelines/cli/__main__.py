"""``python -m pipelines.cli``: the same as the ``bore`` executable."""
from pipelines.cli import main

main()
