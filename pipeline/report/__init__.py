"""The report: its page model and renderers (``page``) and its sections (``sections``)."""
