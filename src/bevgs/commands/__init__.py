"""CLI sub-commands. Each module defines ``register(subparsers)``; heavy imports
happen inside the command's function so ``bevgs --help`` stays fast.

May import: bevgs.cli, bevgs.config, bevgs.data, bevgs.deploy, bevgs.device, bevgs.eval, bevgs.fileio, bevgs.frames, bevgs.infer, bevgs.mapping, bevgs.model, bevgs.outdir, bevgs.plane, bevgs.render, bevgs.sweep, bevgs.train, bevgs.validate
"""
