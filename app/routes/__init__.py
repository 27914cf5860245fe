"""One router per resource: participant pages, admin pages, study API, listener API."""
