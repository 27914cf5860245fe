"""Text from people: participants' and API clients' free text (plain), experimenters'
Markdown page text (rich)."""
