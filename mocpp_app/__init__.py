"""mocpp: multiobjective coverage path planning for inspecting known 3D structures.

Data flow: mesh (geometry.structure) -> candidate grid (geometry.grid) -> edge visibility
(coverage) -> InspectionProblem (problem) -> planners -> run files (runs) -> workbench (app).
"""

__version__ = "0.1.0"
