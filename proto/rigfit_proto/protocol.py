"""rigfit.render/1: the render protocol's constants (after the ZeroMQ guide's MDP.py).

The protocol between the broker (a ROUTER that binds) and render workers (DEALERs that connect).
A message is a multipart ZeroMQ message: frame 0 is a UTF-8 JSON header, then one raw frame per
buffer (see rigfit_proto.framing). No empty delimiter frame: a ROUTER sees [routing_id, header, *buffers].

Every header carries `v` (== PROTOCOL) and `type` (one of MESSAGE_TYPES):

    worker -> broker   READY       {worker_id, rigs, pid}          once per (re)connect
    both ways          HEARTBEAT   {worker_id}                     every heartbeat interval when idle
    broker -> worker   REQUEST     {request_id, rig, poses}        poses: 1..MAX_POSES
    worker -> broker   REPLY       {request_id, images} + buffers  one uint8 image buffer per pose, in order
    worker -> broker   ERROR       {request_id, code, message}     code: one of ERROR_CODES
    both ways          DISCONNECT  {reason}                        the receiver forgets / reconnects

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
MESSAGE_TYPES = (READY, HEARTBEAT, REQUEST, REPLY, ERROR, DISCONNECT)

# Error codes (an ERROR header's "code").
BAD_REQUEST = "bad_request"              # malformed message: not JSON, unknown type, bad field, bad buffers
UNKNOWN_BONE = "unknown_bone"            # a pose names a bone the rig does not have
UNKNOWN_SHAPE_KEY = "unknown_shape_key"  # a pose names a shape key the rig does not have
BAD_VALUE = "bad_value"                  # NaN / inf / out-of-range channel or shape-key value
RIG_NOT_FOUND = "rig_not_found"          # no rig with that sha256 (and no usable path)
RIG_LOAD_FAILED = "rig_load_failed"      # the rig file exists but could not be imported
VERSION_MISMATCH = "version_mismatch"    # the peer speaks another PROTOCOL
INTERNAL = "internal"                    # anything else: a bug on the replying side
ERROR_CODES = (BAD_REQUEST, UNKNOWN_BONE, UNKNOWN_SHAPE_KEY, BAD_VALUE, RIG_NOT_FOUND, RIG_LOAD_FAILED,
               VERSION_MISMATCH, INTERNAL)

MAX_POSES = 256  # poses per REQUEST (and images per REPLY)
