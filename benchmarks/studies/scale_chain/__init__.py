"""How well a window's overlap tells its scale relative to the previous window."""
