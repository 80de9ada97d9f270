"""One module per `gassidy` sub-command; each exposes ``register(subparsers)``.

A module's ``register`` adds its parser and sets ``func`` (args -> exit code) as default.
"""

COMMAND_MODULES = [
    "app.commands.render_demo",
    "app.commands.synth",
    "app.commands.segment",
    "app.commands.config_cmd",
    "app.commands.eval_cmd",
    "app.commands.run",
    "app.commands.bench",
    "app.commands.sweep",
    "app.commands.download",
    "app.commands.export",
]
