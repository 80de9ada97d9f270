# The built-in synthetic dynamic scene (no download; exact poses and masks).
# Same settings as the base for now; keep this file so runs name their dataset config.
inherit_from: base.yaml
