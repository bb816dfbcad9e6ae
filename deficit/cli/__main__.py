"""`python -m deficit.cli ...`, the same as the `deficit` console script."""
from . import main

main()
