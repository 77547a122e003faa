"""One APIRouter per resource; ``coopload.http.app.create_app`` includes each with one line."""
