"""robotd package."""
