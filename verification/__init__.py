"""trustloc verification package."""
