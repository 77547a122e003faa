"""One APIRouter per resource; ``api.app.create_app`` includes each with one line."""
