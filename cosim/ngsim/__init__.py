"""The NGSIM trajectory format: schema, validating reader, atomic writer, SI tracks.

The format
----------
An NGSIM I-80 slot file (``trajectories-0500-0515.txt``: 15 minutes, ~2,000 vehicles, ~1e6 rows) is
plain text, whitespace separated, without a header, one row per vehicle per frame, 18 columns:

    ==  ==============  =====================================================================
     1  Vehicle_ID      integer id, unique within the file
     2  Frame_ID        integer frame number; 10 Hz, so frame f is at f * 0.1 s
     3  Total_Frames    frames the vehicle appears in
     4  Global_Time     ms since the Unix epoch (int64)
     5  Local_X         lateral position [ft] from the left edge of the road
     6  Local_Y         longitudinal position [ft] in the direction of travel
     7  Global_X        state-plane easting [ft]
     8  Global_Y        state-plane northing [ft]
     9  v_Length        vehicle length [ft], > 0
    10  v_Width         vehicle width [ft], > 0
    11  v_Class         1 motorcycle, 2 auto, 3 truck
    12  v_Vel           speed [ft/s]
    13  v_Acc           acceleration [ft/s^2]
    14  Lane_ID         1..6 (1 = leftmost = HOV), 7 = on-ramp / auxiliary lane; 1..8 accepted
    15  Preceding       id of the vehicle ahead in the lane, 0 if none
    16  Following       id of the vehicle behind in the lane, 0 if none
    17  Space_Headway   front-to-front gap to the preceding vehicle [ft]
    18  Time_Headway    [s]; 9999.99 where there is no leader (accepted as is)
    ==  ==============  =====================================================================

Positions (Local_X, Local_Y) are the centre of the FRONT bumper.

The republished CSV (the open-data portal's "NGSIM Vehicle Trajectories") is read too: a header row,
comma separated, more columns (O_Zone, D_Zone, Int_ID, Section_ID, Direction, Movement, Location).
Columns are mapped by header name (case-insensitive, so ``v_length`` is ``v_Length``), extra columns
are ignored, and where there is a Location column only the rows of ``location`` (default "i-80";
compared ignoring case and punctuation, so "I80" matches) are kept.  The variant is detected from
the first line: a header is a first line with a non-numeric field, a comma in it makes it CSV.  Any
header (also on a whitespace file) maps columns by name.  Gzipped files are read transparently.
That CSV holds every recording period of a location in one file; vehicle ids and frame numbers
may repeat across periods, which reads as duplicate rows: select one period with ``time_range``.

Conventions
-----------
- ``NgsimTable.rows`` keeps the file's units (feet, ft/s, ms): it is the format, exactly.  SI units
  and the world frame appear only in `to_tracks` (DESIGN.md §4): world x = 0.3048 * Local_Y (along
  the road), world y = -0.3048 * Local_X (y to the left, 0 at the left edge of lane 1).
- Line numbers in errors are 1-based file lines; a header counts as line 1.
- Validation (each failure is a `NgsimFormatError` naming file, line and field): column count,
  numbers, finiteness, integers where integers are required, v_Length and v_Width > 0, Lane_ID in
  1..8, v_Class in 1..3, no duplicate (Vehicle_ID, Frame_ID) (the second occurrence is reported) and
  consecutive frames per vehicle (the first row after a gap is reported).  Plausibility
  (`Plausibility`, the I-80 study area by default; None turns it off): Local_X / Local_Y inside the
  study area with a margin, v_Vel and v_Acc in range, and between consecutive frames of a vehicle
  no jump faster than the speed limit and no v_Vel change beyond the acceleration limit (the later
  row of such a pair is reported).  A binary, non-text or corrupt gzip file is one error naming it.  With
  ``on_error="raise"`` the first offending line of the file is reported.  With ``on_error="skip"``
  bad rows are dropped and counted by reason (`SKIP_REASONS`); of duplicates that repeat a row
  exactly the first occurrence is kept, but duplicates with different values (two recordings in one
  file, e.g. two slot files concatenated) are refused in both modes, with the same message, since
  either choice would replay a silent mix.  A frame gap is not a bad row: the rows are kept, each gap
  is counted under "frame_gap".
- Gaps and tracks (what a researcher replaying the file expects: no logged car vanishes): `to_tracks`
  fills a gap of up to `MAX_FILL_FRAMES` (1 s) across which the motion is plausible by linear
  interpolation (a bad row dropped in a track costs that row, not the smoothing window around it);
  any other gap (an id reused for a later vehicle, a track lost longer) starts a new segment, and
  `separate_vehicles` makes each segment a vehicle of its own, id v + k * `SEGMENT_ID_STRIDE` for
  segment k >= 1 of NGSIM id v.  `cosim.runtime.world.World` replays every segment that way.
- Global_Time and Total_Frames are not used by the episode but are checked (`WARNING_REASONS`):
  Global_Time must follow one clock of `FRAME_MS` = 100 ms per frame, Total_Frames must be the
  vehicle's row count.  A mismatch is an `NgsimWarning` (file:line of the first offence, the count)
  in both modes, and is kept in `NgsimTable.notes`; it is not an error.
- Memory: before reading, `check_memory` compares the memory the read needs (`MEMORY_FACTOR` times
  the text plus `MEMORY_OVERHEAD`) with what the process can get (MemAvailable, the cgroup limit,
  ``ulimit -v``) and refuses a file too large with one line naming its size and what is available.
- `NgsimFormatError` is a `cosim.errors.InputError`: front ends print its one line and exit 2.
- The reader is vectorised (numpy's C `loadtxt` on ~4 MB blocks, parsed into one preallocated array;
  checks run on pieces of rows).  Only a block that fails to parse is re-read line by line in
  Python, to name the offending line.  A 1e6-row slot reads in ~2 s with a peak of ~2.4x its size.
- The writer writes the whitespace format atomically (a temp file beside the target, then
  `os.replace`), floats with 3 decimals as NGSIM does, integers as integers.  Values with more
  precision than 0.001 are rounded on writing, so read(write(read(f))) == read(f) holds exactly for
  files with at most 3 decimals (NGSIM's own, and everything `write_ngsim` writes).

Modules
-------
One job each; everything public is imported here, so ``from cosim.ngsim import read_ngsim`` is the
way in (the modules are an implementation layout, not separate interfaces):

- `cosim.ngsim.schema`: the columns, units and accepted values (`NGSIM_DTYPE`, `FOOT`, `FRAME_DT`,
  `Plausibility`, ...), `NgsimFormatError`, `NgsimWarning`, `slot_name`;
- `cosim.ngsim.table`: `NgsimTable`;
- `cosim.ngsim.parse`: bytes and lines into numbers (layout detection, fast and slow block parsing);
- `cosim.ngsim.validate`: row checks and their messages, shared by the reader and the writers;
- `cosim.ngsim.reader`: `read_ngsim`, `check_memory`, `available_memory`;
- `cosim.ngsim.writer`: `write_ngsim`, `write_ngsim_csv`;
- `cosim.ngsim.tracks`: `VehicleTrack`, `to_tracks`, `separate_vehicles`.

A test that replaces a module-level name (``monkeypatch.setattr``) patches it in the module that uses
it (e.g. ``cosim.ngsim.reader.available_memory``), not here.
"""

from cosim.ngsim.reader import MEMORY_FACTOR, MEMORY_OVERHEAD, available_memory, check_memory, read_ngsim
from cosim.ngsim.schema import (
    FOOT,
    FRAME_DT,
    FRAME_MS,
    I80_PLAUSIBILITY,
    LANE_IDS,
    MAX_FILL_FRAMES,
    NGSIM_COLUMNS,
    NGSIM_DTYPE,
    SEGMENT_ID_STRIDE,
    SKIP_REASONS,
    VEHICLE_CLASSES,
    WARNING_REASONS,
    NgsimFormatError,
    NgsimWarning,
    Plausibility,
    slot_name,
)
from cosim.ngsim.table import NgsimTable
from cosim.ngsim.tracks import (
    INITIAL_HEADING_SPEED,
    MIN_DISPLACEMENT,
    VehicleTrack,
    separate_vehicles,
    to_tracks,
)
from cosim.ngsim.writer import write_ngsim, write_ngsim_csv

__all__ = [
    "FOOT",
    "FRAME_DT",
    "FRAME_MS",
    "I80_PLAUSIBILITY",
    "INITIAL_HEADING_SPEED",
    "LANE_IDS",
    "MAX_FILL_FRAMES",
    "MEMORY_FACTOR",
    "MEMORY_OVERHEAD",
    "MIN_DISPLACEMENT",
    "NGSIM_COLUMNS",
    "NGSIM_DTYPE",
    "SEGMENT_ID_STRIDE",
    "SKIP_REASONS",
    "VEHICLE_CLASSES",
    "WARNING_REASONS",
    "NgsimFormatError",
    "NgsimTable",
    "NgsimWarning",
    "Plausibility",
    "VehicleTrack",
    "available_memory",
    "check_memory",
    "read_ngsim",
    "separate_vehicles",
    "slot_name",
    "to_tracks",
    "write_ngsim",
    "write_ngsim_csv",
]
