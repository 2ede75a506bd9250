"""harvestcli: offline vision toolkit for apple-harvesting robots."""

__version__ = "0.1.0"
