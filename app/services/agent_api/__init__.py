"""The public agent API: the zero-shot listener and one agent turn, who may call it
(API keys, caption quotas) and what it may disclose while studies run."""
