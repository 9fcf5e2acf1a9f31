"""The Meta-World runner (run.py): the arm closed loop through a CAPE server, with only cape_client and Meta-World."""
