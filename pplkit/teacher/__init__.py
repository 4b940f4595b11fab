"""Online teacher: ``pplkit label``'s score and label models answer preference queries while an agent trains.

* Entry point: :meth:`pplkit.teacher.teacher.Teacher.label` (built by
  :func:`~pplkit.teacher.teacher.load_teacher` from a zoo, zoo.json or checkpoint zip).
* Config: :class:`pplkit.label.config.LabelConfig`, the options of ``pplkit label`` itself.
* Output: :class:`pplkit.teacher.teacher.TeacherAnswer` (labels, scores, standard errors and
  flip probabilities per pair), in memory; no file.

Modules: :mod:`~pplkit.teacher.queries` (segment pairs as arrays and their layout as in-memory
rollouts), :mod:`~pplkit.teacher.teacher` (the teacher), :mod:`~pplkit.teacher.selection`
(uniform, disagreement and entropy query selection), :mod:`~pplkit.teacher.adapters`
(imitation's ``PreferenceGatherer`` and B-Pref's ``get_label``). docs/TEACHER.md has the API
and the mapping of B-Pref's teacher parameters.
"""

from pplkit.teacher.queries import SegmentPairs
from pplkit.teacher.teacher import Teacher, TeacherAnswer, load_teacher

__all__ = ["SegmentPairs", "Teacher", "TeacherAnswer", "load_teacher"]
