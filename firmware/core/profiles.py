"""Board profiles and the budgets the tests enforce (DESIGN.md, "Hardware abstraction")."""

PROFILES = {
    "esp32s3": {"heap": 192 * 1024, "flash": 512 * 1024},
    "esp32": {"heap": 96 * 1024, "flash": 256 * 1024},
}
