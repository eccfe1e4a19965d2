"""The episode log: MCAP writer and reader, recovery and repair of damaged files, runs split in parts,
tables for analysis and replay.

Import the log's API from here (``from morl_control.log import EpisodeLogWriter, read_log``); the
modules behind it (records, writer, reader, parts, repair) are free to move.
"""
from morl_control.log.parts import find_parts, find_run_files, merge_logs, part_info, part_path, read_run
from morl_control.log.reader import is_finished, read_log
from morl_control.log.records import (
    BHF_LEVELS_KN,
    DISCARDED_METADATA_PREFIX,
    FLOAT64_MULTI_ARRAY_DEFINITION,
    N_OBSERVATIONS,
    N_STAGES,
    PART_METADATA,
    ROTATION_METADATA,
    SCHEMA_NAME,
    TOPIC_QOS,
    EpisodeRecord,
    LogContents,
    LogError,
    LogWriteError,
    RecoveryReport,
    RetrainEvent,
    WeightsChange,
    episode_messages,
    offered_qos_profiles_yaml,
    topic_name,
)
from morl_control.log.repair import repair_log, repair_unfinished_logs
from morl_control.log.writer import EpisodeLogWriter

__all__ = [
    "BHF_LEVELS_KN", "DISCARDED_METADATA_PREFIX", "FLOAT64_MULTI_ARRAY_DEFINITION", "N_OBSERVATIONS", "N_STAGES",
    "PART_METADATA", "ROTATION_METADATA", "SCHEMA_NAME", "TOPIC_QOS",
    "EpisodeLogWriter", "EpisodeRecord", "LogContents", "LogError", "LogWriteError", "RecoveryReport",
    "RetrainEvent", "WeightsChange",
    "episode_messages", "find_parts", "find_run_files", "is_finished", "merge_logs", "offered_qos_profiles_yaml",
    "part_info", "part_path", "read_log", "read_run", "repair_log", "repair_unfinished_logs", "topic_name",
]
