"""Design-time tools: what is computed once, before any run (the valve PID's auto-tune)."""
