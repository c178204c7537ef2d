"""Job runtime: the state machine over the job table, the queue, worker processes and the job child."""
