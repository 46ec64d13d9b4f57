"""Layer 4: the viser browser app.

One module a concept: `station` (the one owner of the app's state, no viser), `server` (wires
viser, the station and the panels), `panels` (the GUI panels, typed against `Host`), `view`
(the 3D scene), `training` (the training page), `viewer` (the recording viewer and exports).
The public names are re-exported here.
"""

from tchi_web.app.panels import DEFAULT_PANELS, Host, Panel, Readout, extension_panels
from tchi_web.app.server import TchiApp
from tchi_web.app.station import Display, History, Station
from tchi_web.app.training import TRAINING_PANELS, Trainer
from tchi_web.app.viewer import EXPORT_FORMATS, RecordingViewer, Review, export_recording

__all__ = [
    "DEFAULT_PANELS",
    "EXPORT_FORMATS",
    "TRAINING_PANELS",
    "Display",
    "History",
    "Host",
    "Panel",
    "Readout",
    "RecordingViewer",
    "Review",
    "Station",
    "TchiApp",
    "Trainer",
    "export_recording",
    "extension_panels",
]
