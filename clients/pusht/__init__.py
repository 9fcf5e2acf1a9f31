"""gym-pusht closed loop through a running CAPE server, with only cape_client and gym-pusht:
`python clients/pusht/run.py --url URL`."""
