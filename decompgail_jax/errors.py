"""User-facing errors: one line that names what, which file and which record or field."""


class UserError(Exception):
  """Bad input or a user mistake; `bin/` scripts print it as one line and exit non-zero."""


class CorruptRecordError(UserError):
  """A TFRecord record whose framing or CRC is wrong, or a file that ends mid-record."""

  def __init__(self, path: str, offset: int, what: str):
    self.path, self.offset, self.what = str(path), int(offset), what
    super().__init__(f"{path}: corrupt record at byte offset {offset}: {what}")


class ScenarioError(UserError):
  """A Scenario proto that parses but cannot be used (names the scenario and the field)."""
