"""MPI for train.py: a rank's own process, the messages between ranks, and launching the job. Nothing here
knows what is trained."""
