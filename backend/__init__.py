"""dlolab backend: FastAPI app factory, routes, services, ORM, auth, storage."""
