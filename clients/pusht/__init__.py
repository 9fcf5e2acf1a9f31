"""gym-pusht closed loop through a running CAPE server: `python -m clients.pusht.run --url URL`."""
