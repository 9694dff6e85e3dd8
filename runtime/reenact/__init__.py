"""dwg.runtime.reenact: putting an avatar into a real video (numpy, OpenCV, PyAV; never torch).

Tracks (one type, several readers), removal of the original person, compositing and video I/O.
The per-frame loop is the player's (dwg.runtime.player.render_frames); ``reenact`` is the API,
``dwg-reenact`` (dwg.runtime.reenact.cli) its command line.
"""
from dwg.runtime.reenact.track import Track, TrackError, read_track_npz, save_track  # noqa: F401
from dwg.runtime.reenact.readers import (follow_person, load_track, read_motionx_reenact,  # noqa: F401
                                         read_smplerx, read_tram_track)
from dwg.runtime.reenact.removal import (MedianBackground, dilate, inpaint, read_mask_folder,  # noqa: F401
                                         read_mask_video, remove_person)
from dwg.runtime.reenact.composite import RgbaPngWriter, over, straight_rgba  # noqa: F401
from dwg.runtime.reenact.videoio import AudioMp4Writer, VideoReader, even_size, fit_even  # noqa: F401
from dwg.runtime.reenact.rle import decode_rle, read_rle_masks  # noqa: F401
from dwg.runtime.reenact.silhouette import rasterize_silhouette  # noqa: F401
from dwg.runtime.reenact.reenact import reenact, track_motion  # noqa: F401
