"""Logic the routes call; services raise domain errors (app.services.errors), not HTTP ones."""
