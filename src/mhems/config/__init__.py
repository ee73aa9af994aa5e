"""Configuration files: the strict YAML dialect (:mod:`mhems.config.strict_yaml`) and the
section schema loader (:mod:`mhems.config.sections`) that every ``params/*.yaml`` reader
uses (plant parameters in :mod:`mhems.params`, settings, strategies, DP grids, nodes).
"""

from mhems.config.sections import (MAX_YAML_BYTES, check_sections, check_value, field_spec, load_section,
                                   load_sections, read_yaml)
from mhems.config.strict_yaml import YamlRuleError, load_strict

__all__ = ["MAX_YAML_BYTES", "YamlRuleError", "check_sections", "check_value", "field_spec", "load_section",
           "load_sections", "load_strict", "read_yaml"]
