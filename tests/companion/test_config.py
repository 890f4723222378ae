"""Vehicle config files: the bundled example validates as it stands."""

from pathlib import Path

from companion.config import VehicleConfigModel
from companion.scenario import read_yaml

EXAMPLE = Path(__file__).resolve().parents[2] / "configs" / "vehicle.example.yaml"


def test_the_example_vehicle_config_validates_with_the_defaults_it_documents() -> None:
    data = read_yaml(EXAMPLE, ValueError)
    model = VehicleConfigModel.model_validate(data)
    defaults = VehicleConfigModel.model_fields["failsafe"].default
    assert model.failsafe == defaults, "the example's failsafe section drifted from the defaults"
