"""CLI sub-commands. Each module defines ``register(subparsers)``; heavy imports
happen inside the command's function so ``bevgs --help`` stays fast."""
