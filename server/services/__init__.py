"""What the routes do, without HTTP: each function takes the app state (or a session) and the caller, does
the work, and answers a body of server/schemas.py or raises a Problem with a stable code."""
