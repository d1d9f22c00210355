"""modules_hw package."""
