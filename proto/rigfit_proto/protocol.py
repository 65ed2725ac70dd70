"""rigfit.render/1: the render protocol's constants (after the ZeroMQ guide's MDP.py).

The protocol between the broker (one ROUTER that binds), render workers and clients (DEALERs that
connect to it). A message is a multipart ZeroMQ message: frame 0 is a UTF-8 JSON header, then one raw
frame per buffer (see rigfit_proto.framing). No empty delimiter frame: a ROUTER sees
[routing_id, header, *buffers].

Every header carries `v` (== PROTOCOL) and `type` (one of MESSAGE_TYPES):

    worker -> broker   READY       {worker_id, rigs, current, pid} once per (re)connect
    worker <-> broker  HEARTBEAT   {worker_id}                     every heartbeat interval (a busy worker
                                                                   heartbeats between the poses of a batch)
    client -> broker   REQUEST     {request_id, rig, poses}        poses: 1..MAX_POSES; the broker forwards
    broker -> worker   REQUEST                                     it unchanged to one worker
    worker -> broker   REPLY       {request_id, images} + buffers  one uint8 image buffer per pose, in order;
    broker -> client   REPLY                                       forwarded unchanged
    any    -> any      ERROR       {request_id, code, message, retry_after_s}   code: one of ERROR_CODES
    worker <-> broker  DISCONNECT  {reason}                        the receiver forgets / reconnects
    worker -> broker   RIG_FETCH   {rig, offset, size}             ask for a chunk of a rig bundle
    broker -> worker   RIG_CHUNK   {rig, offset, total} + 1 buffer (or ERROR rig_not_found)
    client -> broker   RIG_PUT     {rig, offset, total} + 1 buffer upload a rig bundle, chunk by chunk
    broker -> client   RIG_ACK     {rig, received, complete}       complete: the broker holds the whole bundle
    client -> broker   STATUS      {}                              answered by STATUS {workers, idle, queued, ...}

A rig is named by the sha256 of its bundle (rigfit_proto.bundle): the files a worker needs, verified
after transfer.

A change that an older peer cannot read needs a new PROTOCOL string; peers refuse another version with
VERSION_MISMATCH rather than guessing.
"""

PROTOCOL = "rigfit.render/1"

# Message types (the header's "type").
READY = "ready"
HEARTBEAT = "heartbeat"
REQUEST = "request"
REPLY = "reply"
ERROR = "error"
DISCONNECT = "disconnect"
RIG_FETCH = "rig_fetch"
RIG_CHUNK = "rig_chunk"
RIG_PUT = "rig_put"
RIG_ACK = "rig_ack"
STATUS = "status"
MESSAGE_TYPES = (READY, HEARTBEAT, REQUEST, REPLY, ERROR, DISCONNECT, RIG_FETCH, RIG_CHUNK, RIG_PUT, RIG_ACK, STATUS)

# Error codes (an ERROR header's "code").
BAD_REQUEST = "bad_request"              # malformed message: not JSON, unknown type, bad field, bad buffers
UNKNOWN_BONE = "unknown_bone"            # a pose names a bone the rig does not have
UNKNOWN_SHAPE_KEY = "unknown_shape_key"  # a pose names a shape key the rig does not have
BAD_VALUE = "bad_value"                  # NaN / inf / out-of-range channel or shape-key value
RIG_NOT_FOUND = "rig_not_found"          # no rig with that sha256 (and no usable path)
RIG_LOAD_FAILED = "rig_load_failed"      # the rig file exists but could not be imported
VERSION_MISMATCH = "version_mismatch"    # the peer speaks another PROTOCOL
INTERNAL = "internal"                    # anything else: a bug on the replying side
BUSY = "busy"                            # the broker's queue is full: retry after retry_after_s
POISON = "poison"                        # the batch was in flight on workers that died: not retried again
RIG_CORRUPT = "rig_corrupt"              # a transferred bundle did not match its sha256
ERROR_CODES = (BAD_REQUEST, UNKNOWN_BONE, UNKNOWN_SHAPE_KEY, BAD_VALUE, RIG_NOT_FOUND, RIG_LOAD_FAILED,
               VERSION_MISMATCH, INTERNAL, BUSY, POISON, RIG_CORRUPT)

MAX_POSES = 256  # poses per REQUEST (and images per REPLY)
CHUNK_SIZE = 1 << 20  # bytes per RIG_CHUNK / RIG_PUT buffer
