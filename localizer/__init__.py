"""trustloc localizer package."""
