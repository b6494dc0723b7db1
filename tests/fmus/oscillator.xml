<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription fmiVersion="2.0" modelName="Oscillator" guid="{0a5c1f3e-0000-4000-8000-05c111a70001}"
  description="damped oscillator with a force input (tests of LinearModel.from_fmu)" numberOfEventIndicators="0">
  <ModelExchange modelIdentifier="Oscillator" providesDirectionalDerivative="true"/>
  <ModelVariables>
    <ScalarVariable name="p" valueReference="0" causality="output" variability="continuous" initial="exact"><Real start="1"/></ScalarVariable>
    <ScalarVariable name="der(p)" valueReference="1" causality="local" variability="continuous" initial="calculated"><Real derivative="1"/></ScalarVariable>
    <ScalarVariable name="v" valueReference="2" causality="local" variability="continuous" initial="exact"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="der(v)" valueReference="3" causality="local" variability="continuous" initial="calculated"><Real derivative="3"/></ScalarVariable>
    <ScalarVariable name="F" valueReference="4" causality="input" variability="continuous"><Real start="0"/></ScalarVariable>
    <ScalarVariable name="k" valueReference="5" causality="parameter" variability="fixed" initial="exact"><Real start="2"/></ScalarVariable>
    <ScalarVariable name="c" valueReference="6" causality="parameter" variability="fixed" initial="exact"><Real start="0.5"/></ScalarVariable>
    <ScalarVariable name="m" valueReference="7" causality="parameter" variability="fixed" initial="exact"><Real start="1"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs><Unknown index="1" dependencies=""/></Outputs>
    <Derivatives>
      <Unknown index="2" dependencies="3"/>
      <Unknown index="4" dependencies="1 3 5"/>
    </Derivatives>
    <InitialUnknowns>
      <Unknown index="2" dependencies="3"/>
      <Unknown index="4" dependencies="1 3 5 6 7 8"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
