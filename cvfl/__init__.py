"""cvfl: clustered vehicular federated learning (Taïk, Mlika & Cherkaoui)."""

__version__ = "0.1.0"
