"""One router per resource: health, scenarios, controllers, runs."""
