"""MCAP bags of mhems runs, without ROS: write (as rosbag2 does), read, recover, inspect.

>>> from mhems.bag import BagWriter, read_messages, schema_text      # doctest: +SKIP
>>> with BagWriter("run.mcap", run_config={"policy": "p.npz"}) as bag:
...     ch = bag.add_topic("/mhems/state", "mhems_interfaces/msg/PlantState")
...     bag.write(ch, cdr_bytes, log_time_ns=t_ns, publish_time_ns=t_ns)
>>> for log_ns, pub_ns, msg in read_messages("run.mcap", "/mhems/state"):
...     print(msg.step, msg.fuel_total_g)

Every chunk read is checked (size, decompression, CRC): a corrupt one is a
:class:`CorruptChunkError` naming it; :func:`recover` keeps the good ones.

``mhems bag info|export|plot|recover`` is :func:`mhems.bag.cli.main` (``play``, ``pause``,
``resume`` start ROS nodes: ``mhems_app.bag_cli``).
"""

from __future__ import annotations

from mhems.bag.errors import BagError, BagWriteError, SchemaNotFoundError
from mhems.bag.reader import (
    BagMessage,
    iter_messages,
    read_messages,
    read_metadata,
    read_summary,
)
from mhems.bag.recover import RecoveryReport, recover
from mhems.bag.check import VerifyReport, verify_bag
from mhems.bag.verify import BadRecord, CorruptChunkError
from mhems.bag.schema import schema_text
from mhems.bag.writer import BagWriter, available_compressions, qos_profile_dict

__all__ = [
    "BadRecord",
    "BagError",
    "BagMessage",
    "BagWriteError",
    "BagWriter",
    "CorruptChunkError",
    "RecoveryReport",
    "SchemaNotFoundError",
    "VerifyReport",
    "available_compressions",
    "iter_messages",
    "qos_profile_dict",
    "read_messages",
    "read_metadata",
    "read_summary",
    "recover",
    "schema_text",
    "verify_bag",
]
