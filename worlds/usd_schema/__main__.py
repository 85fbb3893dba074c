"""Regenerate generatedSchema.usda from the world model."""

from worlds.usd_schema import SCHEMA_FILE, schema_text

SCHEMA_FILE.write_text(schema_text())
print(f"wrote {SCHEMA_FILE}")
