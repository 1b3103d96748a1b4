"""trustloc pipeline package."""
