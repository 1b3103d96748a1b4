"""trustloc confidence package."""
