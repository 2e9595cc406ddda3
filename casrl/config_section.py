"""The base of every configuration section: unknown keys are errors, and late fields keep old run keys."""

from __future__ import annotations

from typing import ClassVar

from pydantic import BaseModel, ConfigDict, SerializerFunctionWrapHandler, model_serializer


class Section(BaseModel):
    """A config section: unknown keys are an error.

    ``added_later`` names fields added after jobs were run without them, whose default
    reproduces what those jobs computed.  At their default they are left out of the dump,
    so a configuration that does not use them keeps the very JSON, hence the checkpoint
    fingerprint and the service's run key, that it had before the field existed.  Such a
    field needs a plain ``default`` (not a ``default_factory``), which the check compares to.
    """

    model_config = ConfigDict(extra="forbid")
    added_later: ClassVar[frozenset[str]] = frozenset()

    # no return annotation: one would replace every section's serialization JSON schema by "object"
    @model_serializer(mode="wrap")
    def _omit_added_later_at_default(self, handler: SerializerFunctionWrapHandler):  # noqa: ANN202
        data = handler(self)
        for name in self.added_later:
            if name in data and getattr(self, name) == type(self).model_fields[name].default:
                del data[name]
        return data
