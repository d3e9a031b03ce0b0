<?xml version="1.0" encoding="UTF-8"?>
<fmiModelDescription
  fmiVersion="2.0"
  modelName="IkfCart"
  guid="{5f0c2a4e-7a0b-4c55-9a8e-1c0a2b7d3e61}"
  description="Rail cart of the paper's rig (double integrator) in C: the paper's motion profile or a drive input"
  author="ikf developers"
  generationTool="ikf cosim.build (C source FMU, compiled with the system compiler)"
  variableNamingConvention="structured"
  numberOfEventIndicators="0">
  <CoSimulation
    modelIdentifier="IkfCart"
    needsExecutionTool="false"
    canHandleVariableCommunicationStepSize="true"
    canInterpolateInputs="false"
    maxOutputDerivativeOrder="0"
    canRunAsynchronuously="false"
    canBeInstantiatedOnlyOncePerProcess="false"
    canNotUseMemoryManagementFunctions="true"
    canGetAndSetFMUstate="true"
    canSerializeFMUstate="true"
    providesDirectionalDerivative="false">
    <SourceFiles>
      <File name="cart.c"/>
    </SourceFiles>
  </CoSimulation>
  <UnitDefinitions>
    <Unit name="m"><BaseUnit m="1"/></Unit>
    <Unit name="m/s"><BaseUnit m="1" s="-1"/></Unit>
    <Unit name="m/s2"><BaseUnit m="1" s="-2"/></Unit>
    <Unit name="s"><BaseUnit s="1"/></Unit>
  </UnitDefinitions>
  <LogCategories>
    <Category name="logStatusError" description="Log messages with fmi2Error status."/>
    <Category name="logStatusDiscard" description="Log messages with fmi2Discard status."/>
  </LogCategories>
  <DefaultExperiment startTime="0" stopTime="16" stepSize="0.01"/>
  <ModelVariables>
    <!-- 1 --><ScalarVariable name="x" valueReference="0" causality="output" variability="continuous" initial="calculated" description="distance of the reflector from the sensor"><Real unit="m"/></ScalarVariable>
    <!-- 2 --><ScalarVariable name="v" valueReference="1" causality="output" variability="continuous" initial="calculated" description="velocity"><Real unit="m/s"/></ScalarVariable>
    <!-- 3 --><ScalarVariable name="a" valueReference="2" causality="output" variability="continuous" initial="calculated" description="acceleration over the next step"><Real unit="m/s2"/></ScalarVariable>
    <!-- 4 --><ScalarVariable name="drive" valueReference="3" causality="input" variability="continuous" description="acceleration command (mode 0), held over the step"><Real unit="m/s2" start="0"/></ScalarVariable>
    <!-- 5 --><ScalarVariable name="x0" valueReference="4" causality="parameter" variability="fixed" initial="exact" description="start distance"><Real unit="m" start="1.05"/></ScalarVariable>
    <!-- 6 --><ScalarVariable name="v0" valueReference="5" causality="parameter" variability="fixed" initial="exact" description="start velocity (mode 0)"><Real unit="m/s" start="0"/></ScalarVariable>
    <!-- 7 --><ScalarVariable name="forward_m" valueReference="6" causality="parameter" variability="fixed" initial="exact" description="first leg, towards the sensor"><Real unit="m" start="0.6"/></ScalarVariable>
    <!-- 8 --><ScalarVariable name="back_m" valueReference="7" causality="parameter" variability="fixed" initial="exact" description="second leg, away from the sensor"><Real unit="m" start="0.35"/></ScalarVariable>
    <!-- 9 --><ScalarVariable name="speed_mps" valueReference="8" causality="parameter" variability="fixed" initial="exact" description="cruise speed (> 0)"><Real unit="m/s" start="0.1"/></ScalarVariable>
    <!-- 10 --><ScalarVariable name="accel_mps2" valueReference="9" causality="parameter" variability="fixed" initial="exact" description="acceleration and deceleration (> 0)"><Real unit="m/s2" start="0.25"/></ScalarVariable>
    <!-- 11 --><ScalarVariable name="rest_s" valueReference="10" causality="parameter" variability="fixed" initial="exact" description="standstill before the first and after the last leg"><Real unit="s" start="0.5"/></ScalarVariable>
    <!-- 12 --><ScalarVariable name="dwell_s" valueReference="11" causality="parameter" variability="fixed" initial="exact" description="standstill between the legs"><Real unit="s" start="1"/></ScalarVariable>
    <!-- 13 --><ScalarVariable name="mode" valueReference="0" causality="parameter" variability="fixed" initial="exact" description="0: driven by the drive input; 1: the paper's motion profile"><Integer start="1"/></ScalarVariable>
  </ModelVariables>
  <ModelStructure>
    <Outputs>
      <Unknown index="1" dependencies=""/>
      <Unknown index="2" dependencies=""/>
      <Unknown index="3" dependencies="4"/>
    </Outputs>
    <InitialUnknowns>
      <Unknown index="1"/>
      <Unknown index="2"/>
      <Unknown index="3"/>
    </InitialUnknowns>
  </ModelStructure>
</fmiModelDescription>
