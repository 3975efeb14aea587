"""The recording side: MCAP channels and schemas, the writer (off the event loop), recovery
of files cut short, review and plots. Uses ``service.tracking`` and nothing of the daemon."""
