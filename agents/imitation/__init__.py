"""Imitation of the MPC teachers: the student (:mod:`.student`), teacher-labelled episodes (:mod:`.collect`), a
distill run directory's files (:mod:`.rundir`), and the commands built on them: DAgger (:mod:`.distill`, ``balarm
distill``), an ensemble of students (:mod:`.ensemble`, ``balarm ensemble``) and the student-teacher diagnosis
(:mod:`.diagnose`, ``balarm diagnose``)."""
